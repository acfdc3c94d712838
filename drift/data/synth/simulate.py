"""Run one seeded SUMO simulation with libsumo and record every agent at 10 Hz (sumo.md)."""

from __future__ import annotations

import gc
import subprocess
import tempfile
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drift.data.synth.demand import EGO_TYPE, TYPE_BY_ID, DemandConfig, write_demand
from drift.data.synth.networks import network_path
from drift.errors import DriftError

STEP_LENGTH = 0.1  # s: 10 Hz, the scorer's state interval
FRAME_STEPS = 5  # 0.5 s frames / 0.1 s steps: scenes see other agents at these steps only
KIND_VEHICLE, KIND_PEDESTRIAN = 0, 1
PEDESTRIAN_DIMS = (0.5, 0.6, 1.75)  # length, width, height of a walking person


@dataclass
class SimLog:
    """The agent states of one simulation that scenes use; rows are in step order.

    Vehicles of the ego type have a row at every step (an ego's window, its rear-axle track);
    every other agent only at the 0.5 s frame steps (``step % FRAME_STEPS == 0``), where a
    scene sees it (scenes.py); recording the rest cost a fifth of the simulation's CPU. At a
    frame step the vehicles come first, then the pedestrians, each in SUMO's id order (its
    subscription results), as scenes list their agents.
    """

    network: str
    agent_names: list[str]  # SUMO ids
    agent_kind: np.ndarray  # (A,) int8 KIND_*
    agent_vtype: list[str]
    agent_dims: np.ndarray  # (A, 3) length, width, height
    agent_route: list[list[str]]  # route edges (vehicles), [] for pedestrians
    row_step: np.ndarray  # (R,) int32
    row_agent: np.ndarray  # (R,) int32
    row_state: (
        np.ndarray
    )  # (R, 6) float64 front-bumper x, y, yaw (rad, CCW from +x), speed, lateral speed, accel
    row_lane: np.ndarray  # (R,) int32 index into lane_names, −1 off-lane
    lane_names: list[str]
    step_start: np.ndarray  # (S + 1,) rows of step s are row_step[step_start[s]:step_start[s+1]]
    tl_ids: list[str]
    tl_states: list[list[str]]  # per step, per tls: SUMO red-yellow-green state string
    teleported: set[str]


def yaw_of_angle(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO angle: degrees clockwise from north → yaw CCW from +x (sumo.md pitfalls)."""
    return np.pi / 2 - np.radians(angle_deg)


def simulate(
    network: str,
    seed: int,
    region_edges: list[str],
    all_edges: list[str],
    walk_edges: list[str],
    edge_length: dict[str, float],
    first_lane: dict[str, str],
    demand: DemandConfig,
    warmup_s: float,
    stop_s: float | None = None,
) -> SimLog:
    """Simulate ``warmup_s + demand.duration_s`` seconds and record every step; with ``stop_s``,
    only the first ``stop_s`` of them (SUMO configured as for the whole run, so every recorded
    step is the whole run's, bit for bit: closed loop's re-simulation of one scene stops there)."""
    import libsumo
    from libsumo import constants as tc

    with tempfile.TemporaryDirectory(prefix="drift-sumo-") as tmp:
        files = demand_files(
            Path(tmp),
            network,
            seed,
            region_edges,
            all_edges,
            walk_edges,
            edge_length,
            first_lane,
            demand,
        )
        end = warmup_s + demand.duration_s
        libsumo.start(sumo_args(network, files, seed, end))
        collect = gc.isenabled()  # the loop makes no reference cycles: no collector passes
        gc.disable()  # over its millions of short-lived result objects
        try:
            stop = end if stop_s is None else min(end, stop_s)
            return _record(libsumo, tc, network, int(round(stop / STEP_LENGTH)))
        finally:
            if collect:
                gc.enable()
            libsumo.close()


def demand_files(
    out_dir: Path,
    network: str,
    seed: int,
    region_edges: list[str],
    all_edges: list[str],
    walk_edges: list[str],
    edge_length: dict[str, float],
    first_lane: dict[str, str],
    demand: DemandConfig,
) -> list[Path]:
    """The seeded, routed demand files of one simulation (routes first), written to ``out_dir``.

    simulate() and the closed loop's live re-run (drift/closed_loop/sumo_run.py) both call this,
    so that a re-run drives the very vehicles of the recorded one."""
    rng = np.random.default_rng(seed)
    files = write_demand(
        out_dir, rng, region_edges, all_edges, walk_edges, edge_length, first_lane, demand
    )
    files[0] = _route_trips(network, files[0], seed)
    return files


def sumo_args(network: str, files: list[Path], seed: int, end: float) -> list[str]:
    """libsumo.start's argument list of a simulation ending at ``end`` s: one function for
    simulate() and the closed loop, which re-runs a recorded simulation past its end; SUMO's
    dynamics before ``end`` do not depend on it (measured bit-equal, issue 18 design §0)."""
    return [
        "sumo",
        "-n", str(network_path(network)),
        "-r", ",".join(str(f) for f in files),
        "--step-length", str(STEP_LENGTH),
        "--lateral-resolution", "0.8",  # sublane model: smooth lane changes (sumo.md)
        "--time-to-teleport", "-1",  # no teleports (sumo.md)
        "--seed", str(seed % 2**31),
        "--begin", "0",
        "--end", str(end),
        "--collision.action", "warn",
        "--max-depart-delay", "30",
        "--ignore-route-errors", "true",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--xml-validation", "never",
        "--device.rerouting.probability", "0",
        "--threads", "1",
    ]  # fmt: skip


def sumo_version() -> str:
    """The SUMO that simulates here, e.g. ``"1.28.0"`` (libsumo says ``"SUMO 1.28.0"``; the
    eclipse-sumo wheel of that version installs it). A log re-simulates bit for bit only under
    the version that built it."""
    import libsumo

    return libsumo.getVersion()[1].removeprefix("SUMO").strip()


def vehicle_dims(libsumo, vehicle_id: str) -> tuple[float, float, float]:  # noqa: ANN001 (libsumo module)
    """Length, width, height of a vehicle: its demand type's (demand.py), else SUMO's with a
    1.5 m height; the recorded log and the live frames (closed loop) take them from here."""
    known = TYPE_BY_ID.get(libsumo.vehicle.getTypeID(vehicle_id))
    if known:
        return (known.length, known.width, known.height)
    return (libsumo.vehicle.getLength(vehicle_id), libsumo.vehicle.getWidth(vehicle_id), 1.5)


def _route_trips(network: str, trips: Path, seed: int) -> Path:
    """Route the trips with duarouter; unroutable ones are dropped (SUMO would insert them with a
    broken two-edge route that blocks a lane forever once teleports are off)."""
    from drift.data.synth.networks import sumo_home

    routes = trips.with_name("routes.rou.xml")
    result = subprocess.run(
        [
            str(sumo_home() / "bin" / "duarouter"),
            "-n", str(network_path(network)),
            "-r", str(trips),
            "-o", str(routes),
            "--ignore-errors", "true",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--seed", str(seed % 2**31),
            "--xml-validation", "never",
            "--write-trips", "false",
        ],
        capture_output=True,
        text=True,
    )  # fmt: skip
    if result.returncode != 0 or not routes.exists():
        raise DriftError(
            f"duarouter failed on {network}: {result.stderr.strip().splitlines()[-1:]}"
        )
    return routes


def subscription_vars(tc) -> tuple[list[int], list[int]]:  # noqa: ANN001 (libsumo.constants)
    """The variables subscribed per vehicle and per person: a row's columns (SimLog.row_state),
    and a vehicle's lane; the recording and the live frames (closed loop) subscribe these."""
    vehicle_vars = [
        tc.VAR_POSITION,
        tc.VAR_ANGLE,
        tc.VAR_SPEED,
        tc.VAR_SPEED_LAT,
        tc.VAR_ACCELERATION,
        tc.VAR_LANE_ID,
    ]
    return vehicle_vars, [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED]


def _record(libsumo, tc, network: str, n_steps: int) -> SimLog:  # noqa: ANN001 (libsumo module)
    vehicle_vars, person_vars = subscription_vars(tc)
    agent_index: dict[str, int] = {}
    names, kinds, vtypes, dims, routes = [], [], [], [], []
    lane_index: dict[str, int] = {}
    lane_names: list[str] = []
    steps, agents, lanes = array("i"), array("i"), array("i")
    step_start = [0]
    tl_ids = list(libsumo.trafficlight.getIDList())
    tl_states: list[list[str]] = []
    teleported: set[str] = set()

    def add_agent(sumo_id: str, kind: int) -> None:
        agent_index[sumo_id] = len(names)
        names.append(sumo_id)
        kinds.append(kind)
        if kind == KIND_VEHICLE:
            vtype = libsumo.vehicle.getTypeID(sumo_id)
            dims.append(vehicle_dims(libsumo, sumo_id))
            routes.append(list(libsumo.vehicle.getRoute(sumo_id)))
            vtypes.append(vtype)
        else:
            dims.append(PEDESTRIAN_DIMS)
            routes.append([])
            vtypes.append("pedestrian")

    # one (n, 6) block per step and int32 columns (array module), turned into arrays once:
    # a Python tuple per row held a 420 s simulation's millions of rows at ~10× their size
    blocks: list[np.ndarray] = []
    egos: dict[str, None] = {}  # ego-type vehicles in the network (an ordered set)
    for step in range(n_steps):
        libsumo.simulationStep()
        for vid in libsumo.simulation.getDepartedIDList():
            libsumo.vehicle.subscribe(vid, vehicle_vars)
            add_agent(vid, KIND_VEHICLE)
            if vtypes[-1] == EGO_TYPE:
                egos[vid] = None
        for pid in libsumo.simulation.getDepartedPersonIDList():
            libsumo.person.subscribe(pid, person_vars)
            add_agent(pid, KIND_PEDESTRIAN)
        teleported.update(libsumo.simulation.getStartingTeleportIDList())
        arrived = libsumo.simulation.getArrivedIDList()
        for vid in arrived:
            egos.pop(vid, None)
        if step % FRAME_STEPS == 0:  # every agent (getAllSubscriptionResults: ids in order)
            vehicles = libsumo.vehicle.getAllSubscriptionResults()
            persons = libsumo.person.getAllSubscriptionResults()
        else:  # between the frames, only the vehicles that can be an ego (SimLog)
            vehicles = {}
            for vid in egos:
                values = libsumo.vehicle.getSubscriptionResults(vid)
                if values:
                    vehicles[vid] = values
            persons = {}
        vvals, pvals = list(vehicles.values()), list(persons.values())
        nv, n = len(vvals), len(vvals) + len(pvals)
        agents.extend([agent_index[vid] for vid in vehicles])
        agents.extend([agent_index[pid] for pid in persons])
        codes = [lane_index.get(values[tc.VAR_LANE_ID]) for values in vvals]
        if None in codes:  # lanes seen for the first time get codes in order of appearance
            for i, values in enumerate(vvals):
                lane = values[tc.VAR_LANE_ID]
                code = lane_index.get(lane)
                if code is None:
                    code = lane_index[lane] = len(lane_names)
                    lane_names.append(lane)
                codes[i] = code
        lanes.extend(codes)
        lanes.extend([-1] * len(pvals))
        block = np.zeros((n, 6), dtype=np.float64)  # x, y, SUMO angle (yaw below), speed, …
        if n:
            block[:, :2] = [v[tc.VAR_POSITION] for v in vvals] + [v[tc.VAR_POSITION] for v in pvals]
            block[:, 2] = [v[tc.VAR_ANGLE] for v in vvals] + [v[tc.VAR_ANGLE] for v in pvals]
            block[:, 3] = [v[tc.VAR_SPEED] for v in vvals] + [v[tc.VAR_SPEED] for v in pvals]
        if nv:  # pedestrians keep lateral speed and acceleration 0
            block[:nv, 4] = [v[tc.VAR_SPEED_LAT] for v in vvals]
            block[:nv, 5] = [v[tc.VAR_ACCELERATION] for v in vvals]
        blocks.append(block)
        steps.extend([step] * n)
        step_start.append(len(steps))
        tl_states.append([libsumo.trafficlight.getRedYellowGreenState(t) for t in tl_ids])
    states = np.concatenate(blocks) if blocks else np.zeros((0, 6), dtype=np.float64)
    del blocks
    states[:, 2] = yaw_of_angle(states[:, 2])

    return SimLog(
        network=network,
        agent_names=names,
        agent_kind=np.asarray(kinds, dtype=np.int8),
        agent_vtype=vtypes,
        agent_dims=np.asarray(dims, dtype=np.float64).reshape(-1, 3),
        agent_route=routes,
        row_step=np.frombuffer(steps, dtype=np.int32).copy(),
        row_agent=np.frombuffer(agents, dtype=np.int32).copy(),
        row_state=states,
        row_lane=np.frombuffer(lanes, dtype=np.int32).copy(),
        lane_names=lane_names,
        step_start=np.asarray(step_start, dtype=np.int64),
        tl_ids=tl_ids,
        tl_states=tl_states,
        teleported=teleported,
    )
