"""drift.scoring.reference.simulation against NAVSIM's official arrays (tests/data/golden, oracle README §5).

v1: interpolated proposals (agent + PDM-Closed reference) and their LQR + bicycle simulation.
v2: the simulator is the same (navsim.md §4.8); its agent simulations are checked for the current frame and
for the frame 0.5 s earlier (``metric_cache_prev`` / ``trajectory_local_prev``).
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drift.scoring.constants import (
    ANGULAR_VELOCITY,
    AX,
    AY,
    HEADING,
    NUM_PROPOSAL_STATES,
    STEERING_RATE,
    VX,
    VY,
    X,
    Y,
)
from drift.scoring.reference.simulation import (
    agent_proposal_states,
    ego_state_array,
    ego_states_arrays,
    interpolate_states,
    local_to_global_poses,
    proposal_sample_times_us,
    reference_proposal_states,
    simulate_proposals,
)

GOLDEN = Path(__file__).parent / "data" / "golden"
ATOL = (
    1e-6  # the acceptance tolerance; the achieved agreement is ~1e-12 (see test_agreement_is_tight)
)
TIGHT = 1e-9
AGENT_INTERVAL_S = 0.5  # golden trajectories: 8 poses at 0.5 s (oracle README §3)


@cache
def golden(version: str) -> dict[str, Any]:
    return json.loads((GOLDEN / f"golden_{version}.json").read_text())


def scene_names(version: str) -> list[str]:
    return [scene["name"] for scene in golden(version)["scenes"]]


def scene(version: str, name: str) -> dict[str, Any]:
    return next(s for s in golden(version)["scenes"] if s["name"] == name)


def frame_inputs(metric_cache: dict[str, Any]) -> tuple[np.ndarray, int, np.ndarray]:
    """Initial state (11,), t₀ in µs and the interpolated PDM-Closed reference (41, 11)."""
    ego = metric_cache["ego_state"]
    initial = ego_state_array(ego)
    times, states = ego_states_arrays(metric_cache["pdm_closed_trajectory"])
    return initial, int(ego["time_us"]), reference_proposal_states(times, states, ego["time_us"])


def agent_states(trajectory_local: list, initial: np.ndarray, t0_us: int) -> np.ndarray:
    """NAVSIM feeds Trajectory.poses (float32) through np.array(..., dtype=np.float64)."""
    poses = np.asarray(trajectory_local, dtype=np.float32).astype(np.float64)
    return agent_proposal_states(
        initial, t0_us, local_to_global_poses(poses, initial[:3]), AGENT_INTERVAL_S
    )


def max_error(actual: np.ndarray, expected: Any) -> float:
    return float(np.max(np.abs(actual - np.asarray(expected, dtype=np.float64))))


def assert_close(actual: np.ndarray, expected: Any, what: str) -> float:
    expected = np.asarray(expected, dtype=np.float64)
    assert actual.shape == expected.shape, what
    np.testing.assert_allclose(actual, expected, rtol=0.0, atol=ATOL, err_msg=what)
    return max_error(actual, expected)


# ------------------------------------------------------------------------------------------------------
# golden v1: interpolation and simulation
# ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", scene_names("v1"))
def test_v1_interpolated_proposals(name: str) -> None:
    sc = scene("v1", name)
    initial, t0_us, reference = frame_inputs(sc["metric_cache"])
    assert_close(reference, sc["pdm_interpolated_states"], f"{name}: pdm_interpolated_states")
    for case in sc["cases"]:
        pred = agent_states(case["trajectory_local"], initial, t0_us)
        assert_close(pred, case["pred_interpolated_states"], f"{name}/{case['name']}: interpolated")


@pytest.mark.parametrize("name", scene_names("v1"))
def test_v1_simulated_proposals(name: str) -> None:
    sc = scene("v1", name)
    initial, t0_us, reference = frame_inputs(sc["metric_cache"])
    for case in sc["cases"]:
        pred = agent_states(case["trajectory_local"], initial, t0_us)
        simulated = simulate_proposals(np.stack([reference, pred]), initial)
        assert simulated.shape == (2, NUM_PROPOSAL_STATES, 11)
        assert_close(
            simulated[0], sc["pdm_simulated_states"], f"{name}/{case['name']}: pdm simulated"
        )
        assert_close(
            simulated[1], case["pred_simulated_states"], f"{name}/{case['name']}: simulated"
        )


# ------------------------------------------------------------------------------------------------------
# golden v2: the same simulator, current and previous frame
# ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", scene_names("v2"))
@pytest.mark.parametrize(
    ("cache_key", "trajectory_key", "states_key"),
    [
        ("metric_cache", "trajectory_local", "pred_simulated_states"),
        ("metric_cache_prev", "trajectory_local_prev", "pred_simulated_states_prev"),
    ],
    ids=["now", "prev"],
)
def test_v2_simulated_proposals(
    name: str, cache_key: str, trajectory_key: str, states_key: str
) -> None:
    sc = scene("v2", name)
    initial, t0_us, reference = frame_inputs(sc[cache_key])
    for case in sc["cases"]:
        pred = agent_states(case[trajectory_key], initial, t0_us)
        simulated = simulate_proposals(np.stack([reference, pred]), initial)
        assert_close(simulated[1], case[states_key], f"{name}/{case['name']}: {states_key}")


def test_agreement_is_tight() -> None:
    """All golden arrays agree far below ATOL: the numerics mirror NAVSIM's (measured ~1e-12)."""
    worst = {"v1 interpolated": 0.0, "v1 simulated": 0.0, "v2 simulated": 0.0}
    for sc in golden("v1")["scenes"]:
        initial, t0_us, reference = frame_inputs(sc["metric_cache"])
        worst["v1 interpolated"] = max(
            worst["v1 interpolated"], max_error(reference, sc["pdm_interpolated_states"])
        )
        preds = [agent_states(c["trajectory_local"], initial, t0_us) for c in sc["cases"]]
        simulated = simulate_proposals(np.stack([reference, *preds]), initial)
        worst["v1 simulated"] = max(
            worst["v1 simulated"], max_error(simulated[0], sc["pdm_simulated_states"])
        )
        for case, pred, sim in zip(sc["cases"], preds, simulated[1:], strict=True):
            worst["v1 interpolated"] = max(
                worst["v1 interpolated"], max_error(pred, case["pred_interpolated_states"])
            )
            worst["v1 simulated"] = max(
                worst["v1 simulated"], max_error(sim, case["pred_simulated_states"])
            )
    for sc in golden("v2")["scenes"]:
        for cache_key, trajectory_key, states_key in (
            ("metric_cache", "trajectory_local", "pred_simulated_states"),
            ("metric_cache_prev", "trajectory_local_prev", "pred_simulated_states_prev"),
        ):
            initial, t0_us, _ = frame_inputs(sc[cache_key])
            preds = [agent_states(c[trajectory_key], initial, t0_us) for c in sc["cases"]]
            simulated = simulate_proposals(np.stack(preds), initial)
            for case, sim in zip(sc["cases"], simulated, strict=True):
                worst["v2 simulated"] = max(worst["v2 simulated"], max_error(sim, case[states_key]))
    assert max(worst.values()) < TIGHT, worst


# ------------------------------------------------------------------------------------------------------
# vectorisation and unit behaviour
# ------------------------------------------------------------------------------------------------------


def scene_proposals(name: str = "curve") -> tuple[np.ndarray, np.ndarray]:
    sc = scene("v1", name)
    initial, t0_us, reference = frame_inputs(sc["metric_cache"])
    preds = [agent_states(c["trajectory_local"], initial, t0_us) for c in sc["cases"]]
    return np.stack([reference, *preds]), initial


@pytest.mark.parametrize("name", ["curve", "intersection_red", "static_obstacle"])
def test_batch_equals_one_at_a_time(name: str) -> None:
    proposals, initial = scene_proposals(name)
    batched = simulate_proposals(proposals, initial)
    for p, proposal in enumerate(proposals):
        alone = simulate_proposals(proposal[None], initial)[0]
        np.testing.assert_allclose(batched[p], alone, rtol=0.0, atol=1e-12)


def test_copies_simulate_identically() -> None:
    proposals, initial = scene_proposals("curve")
    one = simulate_proposals(proposals[3:4], initial)
    copies = simulate_proposals(np.repeat(proposals[3:4], 15, axis=0), initial)
    assert copies.shape == (15, NUM_PROPOSAL_STATES, 11)
    np.testing.assert_allclose(copies, np.repeat(one, 15, axis=0), rtol=0.0, atol=1e-12)


def test_simulation_keeps_initial_state_and_bicycle_invariants() -> None:
    proposals, initial = scene_proposals("static_obstacle")
    simulated = simulate_proposals(proposals, initial)
    np.testing.assert_array_equal(simulated[:, 0], np.broadcast_to(initial, simulated[:, 0].shape))
    assert np.all(simulated[:, 1:, [VY, AY]] == 0.0)
    assert np.all(np.abs(simulated[..., HEADING]) <= np.pi)
    assert np.all(np.isfinite(simulated))


def test_interpolation_wraps_heading_and_clips_times() -> None:
    times = np.array([0, 1_000_000], dtype=np.int64)
    states = np.zeros((2, 11))
    states[:, X] = [0.0, 10.0]
    states[:, HEADING] = [np.pi - 0.1, -np.pi + 0.1]  # crosses ±π: the short way round
    states[:, VX] = [4.0, 0.0]
    states[:, ANGULAR_VELOCITY] = 1.0  # not interpolated by nuPlan: comes back as 0
    states[:, STEERING_RATE] = 1.0
    out = interpolate_states(times, states, np.array([-5, 500_000, 2_000_000]))
    np.testing.assert_allclose(out[:, X], [0.0, 5.0, 10.0])
    np.testing.assert_allclose(out[:, VX], [4.0, 2.0, 0.0])
    np.testing.assert_allclose(np.abs(out[1, HEADING]), np.pi)
    np.testing.assert_allclose(out[[0, 2], HEADING], [np.pi - 0.1, -np.pi + 0.1], atol=1e-14)
    assert np.all(out[:, [ANGULAR_VELOCITY, STEERING_RATE, AX]] == 0.0)


def test_sample_times_truncate_like_navsim() -> None:
    """t₀·1e-6 + arange(0, 4.1, 0.1) in float seconds, then int(t·1e6): off-by-one µs is kept."""
    rng = np.random.default_rng(0)
    truncated = 0
    for t0_us in rng.integers(1_500_000_000_000_000, 1_700_000_000_000_000, size=50):
        times_s = np.arange(0.0, 4.0 + 0.1, 0.1) + int(t0_us) * 1e-6
        expected = [int(t * 1e6) for t in times_s]
        got = proposal_sample_times_us(int(t0_us))
        assert got.tolist() == expected
        truncated += int(np.any(got != t0_us + 100_000 * np.arange(NUM_PROPOSAL_STATES)))
    assert truncated > 0  # the float detour matters for most start times


def test_local_to_global_poses() -> None:
    origin = np.array([100.0, -50.0, np.pi / 2])
    local = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, np.pi / 2], [-1.0, 0.0, np.pi]])
    expected = np.array(
        [[100.0, -49.0, np.pi / 2], [98.0, -50.0, np.pi], [100.0, -51.0, -np.pi / 2]]
    )
    out = local_to_global_poses(local, origin)
    np.testing.assert_allclose(out[:, :2], expected[:, :2], atol=1e-12)
    heading_error = np.angle(np.exp(1j * (out[:, 2] - expected[:, 2])))
    np.testing.assert_allclose(heading_error, 0.0, atol=1e-12)


def test_agent_proposal_holds_last_pose_and_starts_at_initial_state() -> None:
    initial = np.zeros(11)
    initial[VX] = 5.0
    t0_us = 1_630_000_001_500_000
    poses = np.array([[2.5 * (k + 1), 0.0, 0.0] for k in range(4)])  # 2 s of trajectory only
    out = agent_proposal_states(initial, t0_us, poses, AGENT_INTERVAL_S)
    assert out.shape == (NUM_PROPOSAL_STATES, 11)
    np.testing.assert_array_equal(out[0, [X, Y, HEADING, VX]], [0.0, 0.0, 0.0, 5.0])
    np.testing.assert_allclose(out[20:, X], 10.0)  # t ≥ 2 s: clipped to the last pose
    np.testing.assert_allclose(out[5, VX], 0.0, atol=1e-12)  # the poses carry zero velocity
